import json, numpy as np
from PIL import Image
import os
root=os.environ.get('DATA', '.cache/datasets/patrol') + '/episodes'
H={'north':0,'south':1,'east':2,'west':3}
rows={'cam1':[], 'cam2':[]}
for e in range(5):
    ep=f'{root}/ep{e:06d}'
    for line in open(f'{ep}/labels.jsonl'):
        d=json.loads(line)
        ex={x['name']:x for x in d['experts']}
        for cam,c in d['cameras'].items():
            for b in c.get('boxes',[]):
                if b['visible_fraction']<0.6 or (b['x1']-b['x0'])<3: continue
                img=np.asarray(Image.open(f"{ep}/{cam}/rgb/{c['frame']:06d}.png").convert('RGB'),dtype=np.float32)/255
                crop=img[b['y0']:b['y1']+1, b['x0']:b['x1']+1]
                small=np.asarray(Image.fromarray((crop*255).astype(np.uint8)).resize((12,8)),dtype=np.float32)/255
                lum=crop.mean(2); w=lum.shape[1]
                xs=np.arange(w)[None,:]
                lean=((lum*xs).sum()/lum.sum()-(w-1)/2)/max(w,1)
                rows[cam].append((e, H[ex[b['id']]['state']['heading']], small.ravel(), lum.mean(), lean, b['x1']-b['x0']))
def logreg(X,y,Xt,k=4,it=300,lr=0.5,l2=1e-3):
    mu=X.mean(0); sd=X.std(0)+1e-6; X=(X-mu)/sd; Xt=(Xt-mu)/sd
    W=np.zeros((X.shape[1],k)); b=np.zeros(k); Y=np.eye(k)[y]
    for _ in range(it):
        z=X@W+b; z-=z.max(1,keepdims=True); p=np.exp(z); p/=p.sum(1,keepdims=True)
        g=p-Y; W-=lr*(X.T@g/len(X)+l2*W); b-=lr*g.mean(0)
    return (Xt@W+b).argmax(1)
for cam,r in rows.items():
    e=np.array([x[0] for x in r]); y=np.array([x[1] for x in r]); X=np.stack([x[2] for x in r])
    tr=e<4; te=e==4
    pred=logreg(X[tr],y[tr],X[te]); 
    print(cam,'boxes',len(r),'test',te.sum(),'heading acc (12x8 crop logreg)',(pred==y[te]).mean().round(3),'majority',np.bincount(y[te]).max()/te.sum())
    predtr=logreg(X[tr],y[tr],X[tr]); print('  train fit',(predtr==y[tr]).mean().round(3))
    for h,n in H.items():
        m=y==n
        if m.sum(): print('  ',h,m.sum(),'mean lum %.3f lean %+.3f width %.1f'%(np.mean([x[3] for x,mm in zip(r,m) if mm]),np.mean([x[4] for x,mm in zip(r,m) if mm]),np.mean([x[5] for x,mm in zip(r,m) if mm])))
